"""Issue 13's fraction-of-peak and batch-size targets, measured in alternating rounds.

    python benchmarks/alternating.py [--size paper] [--batches 64 256] [--rounds 8]

The guest's speed moves by more than 2x within minutes (benchmarks/README.md, session 12),
so two points timed a minute apart can differ by more than the effect being measured.
Here every program is compiled first, then each round times, one right after another:
the 2048^2 matmul peak, embed (`jit` of `chunked_vmap(model.embed, embedding.CHUNK)`,
the library's embedding path) at each batch B (graphs), and the real train step
(`training.make_stepper`, library defaults) at each batch B (pairs), then the peak again. Each
point's fraction of peak uses the mean of the two peaks that bracket it in its round,
and each round gives a B_large / B_small ratio for embed and for the train step. The
medians over rounds, and the number of rounds in which the larger batch was at least as
fast per item, are the answer; one round's numbers are kept for every point.

FLOPs per graph / per pair come from XLA's cost analysis of one unchunked program (a
loop body is counted once otherwise); they do not depend on the batch.
Results: benchmarks/results/alternating.json.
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
import numpy as np

from acoid_jax import embedding, model, training
from acoid_jax.chunking import chunked_vmap
from acoid_jax.config import TrainConfig
from benchmarks import machine_info
from benchmarks.embed_throughput import SIZES, F, _flops, _timeit, matmul_peak
from benchmarks.train_throughput import _both, pairs_batch


def programs(size: str, batches: list[int]) -> tuple[dict, dict]:
    """({point name: (compiled, args, items per call)}, {"embed"/"train": FLOPs per item})."""
    mcfg, tcfg = SIZES[size], TrainConfig()
    params = model.init(jax.random.key(0), mcfg, F)
    opt = training.make_optimizer(tcfg)
    state = opt.init(params)
    stepper = training.make_stepper(opt, mcfg, tcfg)
    embed = jax.jit(
        lambda p, g: chunked_vmap(lambda x: model.embed(p, x, mcfg), embedding.CHUNK)(g)
    )
    points = {}
    for b in batches:
        pairs = pairs_batch(b, seed=b)
        graphs = pairs.ego  # B graphs
        points[f"embed B={b}"] = (embed.lower(params, graphs).compile(), (params, graphs), b)
        args = (params, state, pairs)
        points[f"train B={b}"] = (stepper.step.lower(*args).compile(), args, b)
    small = pairs_batch(min(batches), seed=0)
    n = min(batches)
    plain = jax.jit(jax.vmap(lambda p, g: model.embed(p, g, mcfg), in_axes=(None, 0)))
    whole = training.make_stepper(opt, mcfg, dataclasses.replace(tcfg, microbatch=0))
    flops = {
        "embed": _flops(plain.lower(params, _both(small)).compile()) / (2 * n),
        "train": _flops(whole.step.lower(params, state, small).compile()) / n,
    }
    return points, flops


def one_round(points: dict, flops: dict, min_time: float) -> dict:
    """{name: items/s and fraction of the bracketing peaks} for one pass over the points."""
    before, _ = matmul_peak(min_time=0.5)
    rates = {}
    for name, (compiled, args, count) in points.items():
        wall, _ = _timeit(compiled, *args, min_time=min_time)
        rates[name] = count / wall
    after, _ = matmul_peak(min_time=0.5)
    peak = 0.5 * (before + after)
    out = {"peak_before": before, "peak_after": after}
    for name, rate in rates.items():
        kind = name.split()[0]
        out[name] = {"per_s": rate, "frac_peak": rate * flops[kind] / 1e9 / peak}
    return out


def summarise(rounds: list[dict], batches: list[int]) -> dict:
    """Medians over rounds of every point's rate and fraction, and the large/small ratios."""
    names = [k for k in rounds[0] if not k.startswith("peak")]
    out = {
        n: {
            "per_s_median": float(np.median([r[n]["per_s"] for r in rounds])),
            "frac_peak_median": float(np.median([r[n]["frac_peak"] for r in rounds])),
            "frac_peak_max": float(np.max([r[n]["frac_peak"] for r in rounds])),
        }
        for n in names
    }
    lo, hi = min(batches), max(batches)
    for kind, (a, b) in {"embed": (lo, hi), "train": (lo, hi)}.items():
        ratios = [r[f"{kind} B={b}"]["per_s"] / r[f"{kind} B={a}"]["per_s"] for r in rounds]
        out[f"{kind} ratio B={b}/B={a}"] = {
            "median": float(np.median(ratios)),
            "rounds_at_least_1": int(sum(x >= 1.0 for x in ratios)),
            "rounds": len(ratios),
            "per_round": ratios,
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="paper", choices=list(SIZES))
    ap.add_argument(
        "--batches", nargs="+", type=int, default=[64, 256], help="graphs (embed), pairs (train)"
    )
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds timed per point")
    ap.add_argument("--out", default="benchmarks/results/alternating.json")
    args = ap.parse_args(argv)
    info = machine_info(platform=platform.platform(), size=args.size, loadavg_start=os.getloadavg())
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    t0 = time.perf_counter()
    points, flops = programs(args.size, args.batches)
    took = time.perf_counter() - t0
    print(
        f"compiled {len(points)} programs in {took:.1f} s; MFLOP per graph "
        f"{flops['embed'] / 1e6:.1f}, per pair {flops['train'] / 1e6:.1f}",
        flush=True,
    )
    rounds = []
    for i in range(args.rounds):
        r = one_round(points, flops, args.min_time)
        rounds.append(r)
        cells = "  ".join(
            f"{n} {v['per_s']:7.1f}/s {100 * v['frac_peak']:4.1f}%"
            for n, v in r.items()
            if not n.startswith("peak")
        )
        peaks = f"{r['peak_before']:5.1f}/{r['peak_after']:5.1f}"
        print(f"round {i}: peak {peaks}  {cells}", flush=True)
    summary = summarise(rounds, args.batches)
    for n, v in summary.items():
        if "ratio" in n:
            print(f"{n}: median {v['median']:.3f}, >= 1 in {v['rounds_at_least_1']}/{v['rounds']}")
        else:
            print(f"{n}: median {v['per_s_median']:.1f}/s, {100 * v['frac_peak_median']:.1f}% "
                  f"of peak (best round {100 * v['frac_peak_max']:.1f}%)")  # fmt: skip
    info["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {**info, "flops_per_item": flops, "rounds": rounds, "summary": summary}
    out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
