"""Dense layers on the valid nodes only (issue 13, item 1): what packing buys.

    python benchmarks/packed_nodes.py [--batch 64] [--reps 10] [--out benchmarks/results]

At the paper's size about 93 % of the embedding's FLOPs are per-node dense layers
(the eight projections W_q, W_k, W_v, W_skip of the two edge types and the semantic
W_b, every layer), linear in the number of grid cells T × O = 160, while a normal-1
window holds about 5 × 18 = 90 valid nodes. Slot capacities (`acoid_jax.buckets`) can
only drop whole slots, and most windows use 26 or more of their 32 (benchmarks/README.md,
"Slot capacities per batch"). This measures the other way: each graph's valid cells are
gathered into C rows (valid first, in grid order), every dense layer runs on those C rows,
and only the attention cores see the [T, O] grid (q, k, v gathered onto it, the output
gathered back). `packed_embed` is that variant of `model.embed`; it must agree with the
library's (printed).

Graphs: synthetic masks at normal-1's documented occupancy (a window's slot count drawn
around 26 of 32, each slot seen in a frame with probability 0.7: about 18 valid cells a
frame), features Gaussian; timing does not depend on the values. For each capacity C the
batch holds graphs of at most C valid cells (batches grouped by node count), and
the library's grid (O = 32, the fixed path) and the packed variant run on the same
graphs: embed (jit(vmap(embed)), --batch graphs) and a gradient of a scalar of m and z
with respect to the parameters (the backward of a train step), side by side, in
alternating calls, median of --reps, with XLA's cost analysis of every program (GFLOP,
GB accessed, transposes: deterministic where the guest's timings are not). The library's
layout before session 20 (`transposed_embed`: the temporal layer on the transposed input)
is timed beside them, and so is the real train step (`training.make_stepper`, 32
pairs) with each of the two layouts. Results: benchmarks/results/packed_nodes.json.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import config, model, nn
from acoid_jax.graph import STGraph
from benchmarks import machine_info

T, O, F = 5, 32, 43
CAPACITIES = (96, 112, 128, 160)


# ------------------------------------------------------------------ the variant


def pack_index(mask: jax.Array, capacity: int):
    """(idx [C] grid cells, valid first in grid order; valid [C]; inv [T*O] each cell's
    packed row, C (a zero row) for a cell not packed). mask: [T, O]."""
    flat = mask.reshape(-1)
    idx = jnp.argsort(~flat, stable=True)[:capacity]
    valid = flat[idx]
    rows = jnp.where(valid, jnp.arange(capacity), capacity)
    inv = jnp.full(flat.shape, capacity, jnp.int32).at[idx].set(rows)
    return idx, valid, inv


def _to_grid(y: jax.Array, inv: jax.Array) -> jax.Array:
    """[C, W] packed rows -> [T, O, W] grid, zeros on cells not packed."""
    ext = jnp.concatenate([y, jnp.zeros((1, y.shape[1]), y.dtype)])
    return ext[inv].reshape(T, O, y.shape[1])


def _attention(p, x_p, attr, emask, heads, act, proj, idx, inv, temporal: bool):
    """`model.edge_attention` with the dense layers on the packed rows x_p [C, Din]."""
    width = p["W_q"]["w"].shape[1]
    scale = 1.0 / math.sqrt(width // heads)

    def grid(y):
        g = _to_grid(y, inv)
        return g.swapaxes(0, 1) if temporal else g  # [G, M, W]

    q = model._heads_first(grid(model._project(p["W_q"], x_p, proj, scale)), heads)
    k = model._heads_first(grid(model._project(p["W_k"], x_p, proj)), heads)
    v = model._heads_first(grid(model._project(p["W_v"], x_p, proj)), heads)
    out = model._attend(q, k, v, p["w_e"].reshape(heads, -1), attr, emask)
    g_, m_ = out.shape[0], out.shape[2]
    out = out.transpose(0, 2, 1, 3).reshape(g_, m_, width)
    out = out.swapaxes(0, 1) if temporal else out  # [T, O, W]
    return act(model._project(p["W_skip"], x_p, proj) + out.reshape(T * O, width)[idx])


def packed_embed(params, g: STGraph, cfg, capacity: int):
    """`model.embed` with every dense layer on the graph's valid cells packed into
    `capacity` rows (at least its valid count, else cells are dropped)."""
    act = nn.activation(cfg.activation)
    s_attr, s_mask, t_attr, t_mask, inc, node_mask = model.edge_inputs(g, cfg)
    idx, valid, inv = pack_index(node_mask, capacity)
    inc_p = inc.reshape(2, -1)[:, idx] & valid
    x = jnp.where(valid[:, None], g.feat.reshape(T * O, -1)[idx], 0.0)
    w_proj = params["proj"]["w"]
    fold = x.shape[-1] <= w_proj.shape[1]
    if not fold:
        x = x @ w_proj
    last = len(params["layers"]) - 1
    for i, p in enumerate(params["layers"]):
        a = act if i < last or getattr(cfg, "last_activation", True) else (lambda h: h)
        proj = w_proj if fold and i == 0 else None
        hs = _attention(p["spat"], x, s_attr, s_mask, cfg.heads, a, proj, idx, inv, False)
        ht = _attention(p["temp"], x, t_attr, t_mask, cfg.heads, a, proj, idx, inv, True)
        score = jnp.tanh(nn.dense(p["sem"]["W_b"], jnp.stack([hs, ht]))) @ p["sem"]["q"]
        beta = jax.nn.softmax(nn.masked_mean(score, inc_p, axis=1))
        x = jnp.where(valid[:, None], beta[0] * hs + beta[1] * ht, 0.0)
    m = nn.l2_normalize(x) if cfg.normalize else x
    m = _to_grid(jnp.where(valid[:, None], m, 0.0), inv)
    zs = model._pool(params["pool"]["spat"], m, node_mask, cfg.pool_ratio)
    zt = model._pool(params["pool"]["temp"], m.swapaxes(0, 1), node_mask.T, cfg.pool_ratio)
    z = beta[0] * zs + beta[1] * zt
    z = nn.l2_normalize(z) if cfg.normalize else z
    return m, z, beta


def _transposed_layer(p, x, edges, heads, act, proj=None):
    """`model._layer` as it was before session 20: the temporal layer on the
    transposed input [O, T, Din], its output transposed back."""
    s_attr, s_mask, t_attr, t_mask, inc, node_mask = edges
    hs = model.edge_attention(p["spat"], x, s_attr, s_mask, heads, act, proj)
    ht = model.edge_attention(p["temp"], x.swapaxes(0, 1), t_attr, t_mask, heads, act, proj)
    beta = model._semantic_weights(p["sem"], hs, ht.swapaxes(0, 1), inc)
    h = beta[0] * hs + beta[1] * ht.swapaxes(0, 1)
    return jnp.where(node_mask[..., None], h, 0.0), beta


@contextlib.contextmanager
def _transposed_layout():
    """`model._layer` replaced by `_transposed_layer` while a program is traced."""
    library_layer, model._layer = model._layer, _transposed_layer
    try:
        yield
    finally:
        model._layer = library_layer


def transposed_embed(params, g: STGraph, cfg):
    """`model.embed` traced with `_transposed_layer` (the same values, bit for bit)."""
    with _transposed_layout():
        return model.embed(params, g, cfg)


# ------------------------------------------------------------------ the graphs


def occupancy(rng: np.random.Generator, n: int) -> np.ndarray:
    """[n, T, O] bool masks near normal-1's occupancy (slots ~ N(26, 4) clipped to
    [12, 32], each seen in a frame with probability 0.7, the current frame at least)."""
    masks = np.zeros((n, T, O), bool)
    for i in range(n):
        slots = int(np.clip(round(rng.normal(26, 4)), 12, O))
        seen = rng.random((T, slots)) < 0.7
        seen[-1, : max(1, slots // 2)] = True
        masks[i, :, :slots] = seen
    return masks


def graphs(rng: np.random.Generator, masks: np.ndarray) -> STGraph:
    n = masks.shape[0]
    pos = rng.uniform(-40, 40, (n, 1, O, 3)).astype(np.float32).repeat(T, 1)
    return STGraph(
        feat=jnp.asarray(rng.standard_normal((n, T, O, F)), jnp.float32),
        pos=jnp.asarray(pos),
        mask=jnp.asarray(masks),
        obj=jnp.asarray(np.where(masks, np.arange(O)[None, None], -1), jnp.int32),
    )


# ------------------------------------------------------------------ timing


def _loss(embed_fn):
    """The jitted gradient of a scalar of m and z of a batch (the backward of a train step
    through the net)."""

    def loss(params, g, target):
        m, z, _ = jax.vmap(embed_fn, in_axes=(None, 0))(params, g)
        return jnp.sum(m * target) + jnp.sum(z)

    return jax.jit(jax.grad(loss))


def _variants(cfg, cap: int) -> dict:
    """{name: embed(params, g) of one graph}: the library, its layout before session 20,
    and the packed variant at capacity `cap`."""
    return {
        "transposed": lambda p, g: transposed_embed(p, g, cfg),
        "library": lambda p, g: model.embed(p, g, cfg),
        "packed": lambda p, g: packed_embed(p, g, cfg, cap),
    }


def _max_diff(a, b) -> float:
    """max |a - b| over the leaves, relative to the largest |a| (a leaf whose gradient
    is zero in exact arithmetic, W_k's bias or ASAP's att_b, is all noise)."""
    pairs = list(zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    scale = max(float(jnp.max(jnp.abs(x))) for x, _ in pairs)
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs) / scale


def _cost(fn, args) -> dict:
    """XLA's cost analysis of the compiled program (deterministic, unlike the timings):
    GFLOP, GB accessed, and the transposes in its HLO."""
    compiled = fn.lower(*args).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {
        "gflop": float(ca.get("flops", 0.0)) / 1e9,
        "gbytes": float(ca.get("bytes accessed", 0.0)) / 1e9,
        "transposes": compiled.as_text().count(" transpose("),
    }


def measure(params, cfg, g: STGraph, target, cap: int, reps: int) -> dict:
    """Graphs/s of embed and of the gradient for every variant, in alternating calls
    (one of each per round, median of `reps`), and each variant's difference from the
    library (outputs; gradients relative to their largest entry)."""
    fns = {}
    for name, f in _variants(cfg, cap).items():
        fns[f"{name}_embed"] = (jax.jit(jax.vmap(f, in_axes=(None, 0))), (params, g))
        fns[f"{name}_grad"] = (_loss(f), (params, g, target))
    cost = {k: _cost(f, a) for k, (f, a) in fns.items()}
    out = {k: jax.block_until_ready(f(*a)) for k, (f, a) in fns.items()}  # compile, warm
    diff = {k: _max_diff(out[k.replace(k.split("_")[0], "library")], v) for k, v in out.items()}
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, (f, a) in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            times[k].append(time.perf_counter() - t)
    n = g.mask.shape[0]
    return {
        k: {"graphs_s": n / float(np.median(v)), "diff": diff[k], **cost[k]}
        for k, v in times.items()
    }


def train_steps(reps: int, batch: int = 32) -> dict:
    """The real train step (`training.make_stepper`, library defaults, paper size, a
    batch of `batch` synthetic pairs) with the library's layer and with
    `_transposed_layer` (traced while it stands in for `model._layer`), compiled, then
    timed in alternating calls: pairs/s of each, median of `reps`."""
    from acoid_jax import training
    from acoid_jax.config import TrainConfig
    from benchmarks.train_throughput import pairs_batch

    mcfg, tcfg = config.ModelConfig(), TrainConfig()
    pairs = pairs_batch(batch, seed=batch)
    params = model.init(jax.random.key(0), mcfg, int(pairs.ego.feat.shape[-1]))
    opt = training.make_optimizer(tcfg)
    state = opt.init(params)
    compiled = {"library": training.make_stepper(opt, mcfg, tcfg).step.lower(params, state, pairs)}
    with _transposed_layout():
        compiled["transposed"] = training.make_stepper(opt, mcfg, tcfg).step.lower(
            params, state, pairs
        )
    compiled = {k: v.compile() for k, v in compiled.items()}
    times = {k: [] for k in compiled}
    for _ in range(reps):
        for k, f in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(f(params, state, pairs))
            times[k].append(time.perf_counter() - t)
    return {k: batch / float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=64, help="graphs per call")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--capacities", default=",".join(map(str, CAPACITIES)))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args(argv)
    caps = [int(c) for c in args.capacities.split(",")]
    cfg = config.ModelConfig()
    params = model.init(jax.random.key(0), cfg, F)
    rng = np.random.default_rng(0)
    pool = occupancy(rng, 20_000)
    counts = pool.sum((1, 2))
    info = machine_info()
    pct = np.percentile(counts, [10, 50, 90]).tolist()
    print(f"{info['cpu']}; load {info['load_avg_1m']}; valid cells per graph: mean "
          f"{counts.mean():.1f}, p10/p50/p90 {pct}")  # fmt: skip
    rows = []
    for lo, cap in zip([0, *caps[:-1]], caps, strict=True):
        pick = np.flatnonzero((counts <= cap) & (counts > lo))
        if pick.size == 0:
            continue
        g = graphs(rng, pool[rng.choice(pick, args.batch)])
        target = jnp.asarray(rng.standard_normal((args.batch, T, O, cfg.width)), jnp.float32)
        got = measure(params, cfg, g, target, cap, args.reps)
        share = float(((counts > lo) & (counts <= cap)).mean())
        row = {"capacity": cap, "valid_cells": [lo + 1, cap], "share_of_graphs": share, **got}
        rows.append(row)
        r = {k: v["graphs_s"] for k, v in got.items()}
        print(
            f"C={cap:3d} (graphs of {lo + 1}-{cap} valid cells, {share:.0%}): embed graphs/s "
            f"transposed {r['transposed_embed']:.0f}, library {r['library_embed']:.0f} "
            f"({r['library_embed'] / r['transposed_embed']:.2f}x), packed "
            f"{r['packed_embed']:.0f} ({r['packed_embed'] / r['library_embed']:.2f}x the "
            f"library); grad graphs/s {r['transposed_grad']:.0f}, {r['library_grad']:.0f} "
            f"({r['library_grad'] / r['transposed_grad']:.2f}x), {r['packed_grad']:.0f} "
            f"({r['packed_grad'] / r['library_grad']:.2f}x); cells {T * O}/{cap} = "
            f"{T * O / cap:.2f}x; max diff from the library "
            f"{max(v['diff'] for v in got.values()):.1e}"
        )
        for k, v in got.items():
            print(f"    {k:16s} {v['gflop']:6.2f} GFLOP {v['gbytes']:5.2f} GB "
                  f"{v['transposes']:4d} transposes")  # fmt: skip
    step = train_steps(args.reps)
    print(f"train step, 32 pairs: transposed {step['transposed']:.1f} pairs/s, library "
          f"{step['library']:.1f} ({step['library'] / step['transposed']:.2f}x)")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    doc = {"machine": info, "batch": args.batch, "reps": args.reps, "rows": rows,
           "valid_cells_mean": float(counts.mean()), "train_step_pairs_s": step}  # fmt: skip
    (args.out / "packed_nodes.json").write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
