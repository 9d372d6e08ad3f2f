"""Other layouts of the attention core, side by side with the library's (issue 13).

    python benchmarks/attention_layouts.py [--reps 30] [--out benchmarks/results]

`benchmarks/op_profile.py` puts a quarter of the train step in layout copies (the
heads-first relayout of q, k, v and the output, and the slot-major swap of the temporal
layer). This times `model.edge_attention` (A: heads first, batched matmuls) against two
layouts that never move the heads axis:
- B: heads trailing, the two products as einsums over [G, M, H, d];
- C: broadcast-multiply and reduce (no dot at all; for tiny groups such as T = 5).
Forward, and the gradient with respect to the parameters and the input, jitted, on the
two group shapes of the paper-size model (width 64, 4 heads): spatial, G = 320 frames
(32 pairs × 2 sides × 5 frames) of M = 32 slots; temporal, G = 2048 slots of M = 5
frames. Each variant must agree with A (max |diff| printed). Best of three rounds of
--reps calls; ratios A / variant (> 1: the variant is faster). Results:
benchmarks/results/attention_layouts.json.
"""

from __future__ import annotations

import argparse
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

from acoid_jax import model, nn
from benchmarks import cpu_model

SHAPES = {"spatial": (320, 32), "temporal": (2048, 5)}
WIDTH, HEADS = 64, 4


def heads_trailing(p, x, attr, emask, heads, act, proj=None):
    """B: `model.edge_attention` with q, k, v kept [G, M, H, d] (einsum products)."""
    g, m, _ = x.shape
    width = p["W_q"]["w"].shape[1]
    d = width // heads
    q = model._project(p["W_q"], x, proj, 1.0 / math.sqrt(d)).reshape(g, m, heads, d)
    k = model._project(p["W_k"], x, proj).reshape(g, m, heads, d)
    v = model._project(p["W_v"], x, proj).reshape(g, m, heads, d)
    w_e = p["w_e"].reshape(heads, d)
    a = jnp.where(emask, attr, 0.0)[:, :, None, :]  # [G, M, 1, N]
    q_e = jnp.einsum("gmhd,hd->gmh", q, w_e)
    logits = jnp.einsum("gmhd,gnhd->gmhn", q, k) + a * q_e[..., None]
    alpha = nn.masked_softmax(logits, emask[:, :, None, :], axis=-1)  # [G, M, H, N]
    e_bar = jnp.sum(alpha * a, axis=-1)
    out = jnp.einsum("gmhn,gnhd->gmhd", alpha, v) + e_bar[..., None] * w_e
    return act(model._project(p["W_skip"], x, proj) + out.reshape(g, m, width))


def broadcast_reduce(p, x, attr, emask, heads, act, proj=None):
    """C: the products as broadcast multiplies and sums (no dot, no relayout)."""
    g, m, _ = x.shape
    width = p["W_q"]["w"].shape[1]
    d = width // heads
    q = model._project(p["W_q"], x, proj, 1.0 / math.sqrt(d)).reshape(g, m, 1, heads, d)
    k = model._project(p["W_k"], x, proj).reshape(g, 1, m, heads, d)
    v = model._project(p["W_v"], x, proj).reshape(g, 1, m, heads, d)
    w_e = p["w_e"].reshape(heads, d)
    a = jnp.where(emask, attr, 0.0)[..., None]  # [G, M, N, 1]
    logits = jnp.sum(q * k, -1) + a * jnp.sum(q * w_e, -1)  # [G, M, N, H]
    alpha = nn.masked_softmax(logits, emask[..., None], axis=2)
    out = jnp.sum(alpha[..., None] * v, axis=2) + jnp.sum(alpha * a, axis=2)[..., None] * w_e
    return act(model._project(p["W_skip"], x, proj) + out.reshape(g, m, width))


VARIANTS = {"A_heads_first": model.edge_attention, "B_heads_trailing": heads_trailing}
VARIANTS["C_broadcast_reduce"] = broadcast_reduce


def inputs(g: int, m: int, seed: int = 0):
    r = np.random.default_rng(seed)

    def dense(i, o):
        return {"w": jnp.asarray(r.normal(size=(i, o)) / np.sqrt(i), jnp.float32),
                "b": jnp.zeros(o, jnp.float32)}  # fmt: skip

    p = {k: dense(WIDTH, WIDTH) for k in ("W_q", "W_k", "W_v", "W_skip")}
    p["w_e"] = jnp.asarray(r.normal(size=(WIDTH,)), jnp.float32)
    x = jnp.asarray(r.normal(size=(g, m, WIDTH)), jnp.float32)
    attr = jnp.asarray(r.normal(size=(g, m, m)), jnp.float32)
    return p, x, attr, jnp.asarray(r.random((g, m, m)) < 0.7)


def best_time(fn, args, reps: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            out = fn(*args)
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t0) / reps)
    return min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    act = jax.nn.gelu
    doc = {"cpu": cpu_model(), "width": WIDTH, "heads": HEADS, "rows": []}
    print(f"CPU: {doc['cpu']}")
    for name, (g, m) in SHAPES.items():
        p, x, attr, emask = inputs(g, m)
        ref = model.edge_attention(p, x, attr, emask, HEADS, act)
        base = None
        for vname, f in VARIANTS.items():

            def loss(p, x, f=f, attr=attr, emask=emask):
                return jnp.sum(f(p, x, attr, emask, HEADS, act) ** 2)

            diff = float(jnp.max(jnp.abs(f(p, x, attr, emask, HEADS, act) - ref)))
            fwd = best_time(jax.jit(loss), (p, x), args.reps)
            grad = best_time(jax.jit(jax.grad(loss, argnums=(0, 1))), (p, x), args.reps)
            base = base or (fwd, grad)
            row = dict(shape=name, groups=g, nodes=m, variant=vname, max_abs_diff=diff,
                       fwd_ms=fwd * 1e3, grad_ms=grad * 1e3,
                       fwd_ratio=base[0] / fwd, grad_ratio=base[1] / grad)  # fmt: skip
            doc["rows"].append(row)
            print(f"{name:8s} {vname:20s} |diff| {diff:.1e}  fwd {fwd * 1e3:7.2f} ms "
                  f"(A/x {row['fwd_ratio']:.2f})  grad {grad * 1e3:7.2f} ms "
                  f"(A/x {row['grad_ratio']:.2f})")  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "attention_layouts.json").write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
