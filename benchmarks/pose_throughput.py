"""Throughput of jit(vmap(pose.ransac_2d)) in pairs/s at a few RANSAC iteration counts.

    python benchmarks/pose_throughput.py [--batch 256] [--slots 32] [--iters 16 64 256]
                                         [--min-time 1.0] [--out DIR]

Synthetic pairs: a random rigid transform per pair, O correspondences of which about 80 %
are valid and 30 % of the valid ones are outliers, 0.1 m noise on the inliers. Compile
time (lower + compile) is reported apart; steady state is the median of warm calls with
block_until_ready. The pose success rate of each batch is printed as a sanity check. With
--out the results are written to DIR/pose_throughput.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import pose as P
from benchmarks import (
    machine_info,
    md_table,
    timeit,
    write_json,
)


def synthetic_pairs(seed: int, batch: int, slots: int, p_valid=0.8, p_out=0.3, noise=0.1):
    """(src, dst [B, O, 2], valid [B, O], true Pose2D with [B] leaves), NumPy/host."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, batch)
    t = rng.uniform(-40, 40, (batch, 2))
    src = rng.uniform(-50, 50, (batch, slots, 2))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    dst = np.stack([c * src[..., 0] - s * src[..., 1], s * src[..., 0] + c * src[..., 1]], -1)
    dst = dst + t[:, None, :] + rng.normal(0, noise, dst.shape)
    out = rng.random((batch, slots)) < p_out
    dst = np.where(out[..., None], rng.uniform(-60, 60, dst.shape), dst)
    valid = rng.random((batch, slots)) < p_valid
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    true = P.Pose2D(f32(yaw), f32(t), np.ones(batch, bool))
    return f32(src), f32(dst), valid, true


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--slots", type=int, default=32)
    ap.add_argument("--iters", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--inlier-m", type=float, default=1.0)
    ap.add_argument("--min-inliers", type=int, default=3)
    ap.add_argument("--min-time", type=float, default=1.0)
    ap.add_argument("--out", default=None, help="write pose_throughput.json here")
    args = ap.parse_args(argv)

    info = machine_info()
    print(f"cpu: {info['cpu']} ({info['cores']} cores, load {info['load_avg_1m']})")
    print(f"jax {info['jax']}, numpy {info['numpy']}, device {info['device']}")
    print(f"B={args.batch} pairs, O={args.slots} correspondences, inlier {args.inlier_m} m")

    src, dst, valid, true = synthetic_pairs(0, args.batch, args.slots)
    keys = jax.random.split(jax.random.key(0), args.batch)
    thr = np.float32(args.inlier_m)
    mn = np.int32(args.min_inliers)
    rows = []
    for iters in args.iters:

        def solve(s, d, v, k, thr, mn, iters=iters):
            one = lambda s, d, v, k: P.ransac_2d(  # noqa: E731
                s, d, v, k, iters=iters, inlier_m=thr, min_inliers=mn
            )
            return jax.vmap(one)(s, d, v, k)

        t0 = time.perf_counter()
        compiled = jax.jit(solve).lower(src, dst, valid, keys, thr, mn).compile()
        compile_s = time.perf_counter() - t0
        sec, reps, _ = timeit(compiled, src, dst, valid, keys, thr, mn, min_time=args.min_time)
        est = compiled(src, dst, valid, keys, thr, mn)
        t_err, yaw_err = jax.vmap(P.pose_error)(est.pose, jax.tree.map(jnp.asarray, true))
        summ = P.pose_summary(t_err, yaw_err, est.ok)
        rows.append(
            dict(
                iters=iters,
                compile_s=compile_s,
                ms_per_batch=sec * 1e3,
                us_per_pair=sec / args.batch * 1e6,
                pairs_per_s=args.batch / sec,
                reps=reps,
                success=summ.success_rate,
                median_t_err=summ.median_t_err,
            )
        )
    cols = [
        ("iters", "iters", "d"),
        ("compile_s", "compile s", ".2f"),
        ("ms_per_batch", "ms / batch", ".2f"),
        ("us_per_pair", "µs / pair", ".1f"),
        ("pairs_per_s", "pairs / s", ",.0f"),
        ("reps", "reps", "d"),
        ("success", "pose success", ".3f"),
        ("median_t_err", "median t err m", ".3f"),
    ]
    print(md_table(rows, cols))
    if args.out:
        path = write_json(
            "pose_throughput.json", dict(machine=info, args=vars(args), rows=rows), args.out
        )
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
