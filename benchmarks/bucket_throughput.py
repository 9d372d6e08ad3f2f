"""Slot capacities per batch (issue 13): embed and train-step pairs/s at a dataset's own
object counts, with and without `acoid_jax.buckets`, side by side in one process.

    python benchmarks/bucket_throughput.py --data data/cache/normal-1-<hash> \
        [--buckets off auto 16,20,24,28] [--pairs 2048] [--steps 60] [--reps 3]
    python benchmarks/bucket_throughput.py --data ... --buckets off@32 off@16 off@8

For each setting BUCKETS[@MICROBATCH] (`train.buckets` syntax, "off" being the fixed
O = data.slots path; `train.microbatch`, default 32: pairs per gradient chunk of the
batch of 32) it measures, at the paper's model size:
- embed: `embedding.embed_split` over the first --pairs pairs of the training split
  (both windows of every pair; batch 64), pairs/s;
- train: --steps real train steps (`training.make_stepper`, batch 32, the batches
  `training.batches` draws: grouped by capacity when on), pairs/s.
Every setting is compiled and warmed up first (one pass over each of its shapes), then
the settings are timed in turn, --reps rounds, and each rate is the median round; so
each ratio to "off" is measured side by side under the same load. It also prints the
pairs' slot occupancy and the share of pairs at each capacity, and checks the train step
compiled once per capacity. Results: benchmarks/results/bucket_throughput.json.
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
import numpy as np

from acoid_jax import buckets, config, embedding, model, pipeline, training
from benchmarks import machine_info


def setting(name: str, data, mcfg, steps: int, pairs: int):
    """(embed(), train() -> seconds, info) for one capacity setting, compiled and warm."""
    caps_text, _, mb = name.partition("@")
    tcfg = config.TrainConfig(
        batch=32, buckets=caps_text, microbatch=int(mb or 32), loss="contrastive", lr=1e-3
    )
    caps = training.capacities(tcfg, data)
    params = model.init(jax.random.key(0), mcfg, int(data.ego.feat.shape[-1]))
    opt = training.make_optimizer(tcfg)
    state = opt.init(params)
    stepper = training.make_stepper(opt, mcfg, tcfg)
    batch_at, shapes = training.batches(tcfg, data)
    probe = data.take(np.arange(min(pairs, data.size)))
    host = [batch_at(s) for s in range(steps)]
    seen = {}
    for b in host:  # compile every shape once
        seen.setdefault(b.ego.mask.shape[-1], b)
    for b in seen.values():
        jax.block_until_ready(stepper.step(params, state, b))
    emb_caps = caps if len(caps) > 1 else None

    def embed() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(embedding.embed_split(params, mcfg, probe, 64, emb_caps))
        return time.perf_counter() - t0

    def train() -> float:
        p, s = params, state
        t0 = time.perf_counter()
        for b in host:
            p, s, loss, _ = stepper.step(p, s, b)
        jax.block_until_ready(loss)
        return time.perf_counter() - t0

    embed()  # compile the embedding programs
    shares = {}
    if len(caps) > 1:
        cap = buckets.capacity_of(buckets.pair_occupancy(data.pair), caps)
        shares = {int(c): float(np.mean(cap == c)) for c in caps}
    info = {"capacities": list(caps), "pair_share": shares, "train_shapes": sorted(seen),
            "train_traces": stepper.n_traces(), "max_traces": shapes}  # fmt: skip
    return embed, train, info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a dataset folder (python -m acoid_jax.dataset)")
    ap.add_argument("--buckets", nargs="+", default=["off", "auto", "16,20,24,28"])
    ap.add_argument("--pairs", type=int, default=2048, help="pairs embedded per round")
    ap.add_argument("--steps", type=int, default=60, help="train steps per round")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/bucket_throughput.json")
    args = ap.parse_args(argv)
    if args.buckets[0].partition("@")[0] != "off":
        args.buckets = ["off", *args.buckets]
    cfg = config.Config()
    data = pipeline.splits(cfg, args.data, ("train",))["train"]
    mcfg = cfg.model  # the paper's size
    occ = buckets.pair_occupancy(data.pair)
    info = machine_info(
        data=str(args.data),
        pairs=int(data.size),
        occupancy_percentiles={p: float(np.percentile(occ, p)) for p in (10, 25, 50, 75, 90)},
        mean_valid_per_frame=float(data.ego.mask[:, -1].sum(-1).mean()),
    )
    print(json.dumps(info))
    runs = {name: setting(name, data, mcfg, args.steps, args.pairs) for name in args.buckets}
    times = {name: {"embed": [], "train": []} for name in runs}
    for _ in range(args.reps):
        for name, (embed, train, _) in runs.items():
            times[name]["embed"].append(embed())
            times[name]["train"].append(train())
    rows = []
    n_embed = min(args.pairs, data.size)
    for name, (_, _, meta) in runs.items():
        row = {
            "buckets": name,
            **meta,
            "embed_pairs_per_s": n_embed / float(np.median(times[name]["embed"])),
            "train_pairs_per_s": 32 * args.steps / float(np.median(times[name]["train"])),
        }
        rows.append(row)
    base = rows[0]
    for row in rows:
        row["embed_vs_off"] = row["embed_pairs_per_s"] / base["embed_pairs_per_s"]
        row["train_vs_off"] = row["train_pairs_per_s"] / base["train_pairs_per_s"]
        print(
            f"{row['buckets']:>12s} caps {row['capacities']}: embed {row['embed_pairs_per_s']:7.1f}"
            f" pairs/s ({row['embed_vs_off']:.2f}x), train {row['train_pairs_per_s']:6.1f} pairs/s"
            f" ({row['train_vs_off']:.2f}x); train traces {row['train_traces']}"
            f" for shapes {row['train_shapes']}; pairs per capacity {row['pair_share']}",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**info, "rows": rows, "times": times}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
