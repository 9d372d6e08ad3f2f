"""The train step on one host device against N forced host devices, side by side.

    python benchmarks/host_devices.py [--devices 2] [--batch 32] [--sizes paper small]
                                      [--rounds 4] [--reps 5]

One process is started with ``--xla_force_host_platform_device_count=N``; the same train
step (``train.make_stepper``, the default loss and micro-batch) is compiled on a mesh of
the first device and on a mesh of all N, and the two are timed in alternating rounds
(each round: `reps` steps of one, then of the other), so a change of the guest's speed
hits both. Reported: pairs/s of each (median over the rounds), their ratio, the largest
parameter difference after one step from the same start (the sharded batch sums the
gradient in another order, so only ~1e-6 is expected), and the traces of each step
(1: no retrace on a new batch).

Why: one XLA CPU device runs a step's ops one after the other, each op spread over the
cores by its own thread pool; the backward's many small ops do not keep two cores busy.
With two devices each core runs its half of the batch.
Results: benchmarks/results/host_devices.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import cpu_model  # light: jax is not imported before the device count is set


def _force_devices(n: int) -> None:
    """Must run before jax creates its CPU client (i.e. before the first jax import)."""
    if "jax" in sys.modules:
        raise RuntimeError("host_devices: jax was imported before the device count was set")
    flag = f"--xla_force_host_platform_device_count={n}"
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def measure(sizes, batch: int, n_dev: int, rounds: int, reps: int) -> list[dict]:
    import jax
    import numpy as np
    from jax.sharding import Mesh

    from acoid_jax import model, train
    from acoid_jax.config import TrainConfig

    try:
        from benchmarks.embed_throughput import SIZES
        from benchmarks.train_throughput import F, pairs_batch
    except ModuleNotFoundError:  # pragma: no cover - script mode
        from embed_throughput import SIZES
        from train_throughput import F, pairs_batch

    devices = jax.devices()
    if len(devices) < n_dev:
        raise SystemExit(f"asked for {n_dev} host devices, jax has {len(devices)}")
    rows = []
    for size in sizes:
        mcfg, tcfg = SIZES[size], TrainConfig(batch=batch)
        opt = train.make_optimizer(tcfg)
        params0 = model.init(jax.random.key(0), mcfg, F)
        pairs, other = pairs_batch(batch), pairs_batch(batch, seed=1)
        runs = {}
        for n in (1, n_dev):
            st = train.make_stepper(opt, mcfg, tcfg, mesh=Mesh(np.array(devices[:n]), ("data",)))
            p = jax.device_put(params0, st.replicated)
            s = jax.device_put(opt.init(params0), st.replicated)
            batch_in = jax.device_put(pairs, st.batch_sharding)
            t0 = time.perf_counter()
            out = jax.block_until_ready(st.step(p, s, batch_in))  # compile + first step
            compile_s = time.perf_counter() - t0
            jax.block_until_ready(st.step(p, s, jax.device_put(other, st.batch_sharding)))
            runs[n] = dict(st=st, args=(p, s, batch_in), first=out[0], compile_s=compile_s)
        times = {n: [] for n in runs}
        for _ in range(rounds):
            for n, r in runs.items():
                t0 = time.perf_counter()
                for _ in range(reps):
                    jax.block_until_ready(r["st"].step(*r["args"]))
                times[n].append((time.perf_counter() - t0) / reps)
        diff = max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for a, b in zip(
                jax.tree_util.tree_leaves(runs[1]["first"]),
                jax.tree_util.tree_leaves(runs[n_dev]["first"]),
                strict=True,
            )
        )
        med = {n: float(np.median(t)) for n, t in times.items()}
        row = dict(
            size=size,
            batch=batch,
            microbatch=tcfg.microbatch,
            devices=n_dev,
            pairs_per_s_1=batch / med[1],
            pairs_per_s_n=batch / med[n_dev],
            speedup=med[1] / med[n_dev],
            rounds_s_1=times[1],
            rounds_s_n=times[n_dev],
            max_param_diff=diff,
            traces_1=runs[1]["st"].n_traces(),
            traces_n=runs[n_dev]["st"].n_traces(),
            compile_s_1=runs[1]["compile_s"],
            compile_s_n=runs[n_dev]["compile_s"],
        )
        print(
            f"{size:5s} B={batch} microbatch={tcfg.microbatch}: 1 device "
            f"{row['pairs_per_s_1']:.1f} pairs/s, {n_dev} devices {row['pairs_per_s_n']:.1f} "
            f"pairs/s ({row['speedup']:.2f}x); params after one step differ by {diff:.1e}; "
            f"traces {row['traces_1']} / {row['traces_n']}",
            flush=True,
        )
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--sizes", nargs="+", default=["paper", "small"], choices=("paper", "small"))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "host_devices.json"))
    args = ap.parse_args(argv)
    _force_devices(args.devices)
    load0 = os.getloadavg()
    print(f"cpu={cpu_model()} cores={os.cpu_count()} loadavg_start={load0}", flush=True)
    rows = measure(args.sizes, args.batch, args.devices, args.rounds, args.reps)
    meta = dict(
        cpu=cpu_model(),
        cores=os.cpu_count(),
        loadavg_start=load0,
        loadavg_end=os.getloadavg(),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
