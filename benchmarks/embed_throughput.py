"""Throughput of jit(vmap(model.embed)) in graphs/s, against this machine's matmul peak.

    python benchmarks/embed_throughput.py [--batches 1 64 256 1024] [--sizes paper small]
    python benchmarks/embed_throughput.py --batches 64 256 --chunks 0 32 64  # issue 13

`--chunks`: 0 is the plain jit(vmap(embed)); C > 0 embeds the batch as chunks of C
graphs in one program (`acoid_jax.chunking.chunked_vmap`), measured side by side.

Sizes: "paper" (T=5, O=32, F=64 -> 256, width 128, 4 heads, 3 layers) and "small"
(width 64, 2 layers). Compile time is reported apart; steady state is timed with
block_until_ready after a warm-up. FLOPs per graph come from XLA's cost analysis of the
compiled program; the f32 matmul peak is measured in the same run (2048^2 jnp matmul),
beside every point, so the fraction of peak holds even on a noisy shared machine; both
wall-clock and process-CPU rates are reported, and graphs/s projected to the nominal
peak of an idle machine (--nominal-peak) at the same fraction. Results are printed and
written to benchmarks/results/embed_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import model
from acoid_jax.chunking import chunked_vmap
from acoid_jax.config import ModelConfig
from acoid_jax.graph import STGraph
from benchmarks import machine_info

SIZES = {
    "paper": ModelConfig(in_proj=256, width=128, heads=4, layers=3),
    "small": ModelConfig(in_proj=256, width=64, heads=4, layers=2),
}
T, O, F = 5, 32, 64


def random_batch(key, batch: int, p_valid: float = 0.7) -> STGraph:
    """A batch of random graphs, about p_valid of the cells valid."""
    kf, kp, km = jax.random.split(key, 3)
    mask = jax.random.bernoulli(km, p_valid, (batch, T, O))
    feat = jax.random.normal(kf, (batch, T, O, F), jnp.float32)
    pos = jax.random.normal(kp, (batch, T, O, 3), jnp.float32) * 20.0
    obj = jnp.where(mask, jnp.arange(O), -1).astype(jnp.int32)
    return STGraph(feat, pos, mask, obj)


def _timeit(fn, *args, min_time: float, min_reps: int = 3) -> tuple[float, float]:
    """Median (wall, process CPU) seconds per call of fn(*args), warm.

    CPU time is reported beside wall time because the machine is shared: on a loaded
    2-core box wall time measures the neighbours as much as the code.
    """
    jax.block_until_ready(fn(*args))
    walls, cpus = [], []
    start = time.perf_counter()
    while len(walls) < min_reps or time.perf_counter() - start < min_time:
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus))


def matmul_peak(n: int = 2048, min_time: float = 1.0) -> tuple[float, float]:
    """Measured f32 matmul GFLOP/s of this machine (jnp, jitted): (per wall s, per CPU s)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul)
    wall, cpu = _timeit(f, a, b, min_time=min_time)
    return 2 * n**3 / wall / 1e9, 2 * n**3 / cpu / 1e9


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax returned one dict per program
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def bench(cfg: ModelConfig, batch: int, min_time: float, chunk: int = 0) -> dict:
    params = model.init(jax.random.key(0), cfg, F)
    graphs = random_batch(jax.random.key(batch), batch)
    fn = jax.jit(lambda p, g: chunked_vmap(lambda x: model.embed(p, x, cfg), chunk)(g))
    t0 = time.perf_counter()
    compiled = fn.lower(params, graphs).compile()
    compile_s = time.perf_counter() - t0
    if chunk:  # XLA's cost analysis counts a loop body once: count one plain chunk
        plain = jax.jit(jax.vmap(lambda p, g: model.embed(p, g, cfg), in_axes=(None, 0)))
        flops = _flops(plain.lower(params, jax.tree.map(lambda a: a[:chunk], graphs)).compile())
        flops /= chunk
    else:
        flops = _flops(compiled) / batch
    wall, cpu = _timeit(compiled, params, graphs, min_time=min_time)
    return {
        "batch": batch,
        "chunk": chunk,
        "compile_s": compile_s,
        "graphs_per_s": batch / wall,
        "graphs_per_cpu_s": batch / cpu,
        "mflop_per_graph": flops / 1e6,
        "gflop_per_s": flops * batch / wall / 1e9,
        "gflop_per_cpu_s": flops * batch / cpu / 1e9,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 64, 256, 1024])
    ap.add_argument("--chunks", nargs="+", type=int, default=[0], help="0: plain vmap")
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds timed per point")
    ap.add_argument("--out", default="benchmarks/results/embed_throughput.json")
    ap.add_argument(
        "--nominal-peak",
        type=float,
        default=250.0,
        help="GFLOP/s of an idle machine of this kind (DESIGN: 250-280), for the projection",
    )
    args = ap.parse_args(argv)

    info = machine_info(platform=platform.platform())
    print(" ".join(f"{k}={v}" for k, v in info.items()))
    rows = []
    for size in args.sizes:
        for batch, chunk in ((b, c) for b in args.batches for c in args.chunks):
            if 0 < batch <= chunk:
                continue  # the plain vmap again
            peak, peak_cpu = matmul_peak()  # re-measured beside every point: the load drifts
            row = {"size": size, **bench(SIZES[size], batch, args.min_time, chunk)}
            row["peak_gflop_per_s"], row["peak_gflop_per_cpu_s"] = peak, peak_cpu
            row["frac_peak"] = row["gflop_per_s"] / peak
            row["frac_peak_cpu"] = row["gflop_per_cpu_s"] / peak_cpu
            # What graphs/s would be at the nominal peak, same fraction achieved.
            row["graphs_per_s_at_nominal_peak"] = row["graphs_per_s"] * args.nominal_peak / peak
            rows.append(row)
            print(
                f"{size:6s} B={batch:5d} chunk={chunk:3d} {row['graphs_per_s']:8.1f} graphs/s "
                f"({row['graphs_per_cpu_s']:7.1f}/CPU-s) {row['mflop_per_graph']:6.1f} MFLOP/graph "
                f"{100 * row['frac_peak']:4.1f}% of peak {peak:5.1f} GFLOP/s "
                f"({100 * row['frac_peak_cpu']:4.1f}% per CPU-s) "
                f"-> {row['graphs_per_s_at_nominal_peak']:7.1f} graphs/s at "
                f"{args.nominal_peak:.0f} GFLOP/s  compile {row['compile_s']:.1f}s",
                flush=True,
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**info, "nominal_peak": args.nominal_peak, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
