"""Per-op profile of the train step on the CPU (issue 13): where XLA's time goes.

    python benchmarks/op_profile.py [--batch 32] [--steps 5] [--size paper]

Runs the real train step (`training.make_stepper`, library defaults) warm, traces
--steps calls with `jax.profiler`, reads the trace back (`jax.profiler.ProfileData`)
and sums every XLA op's time over the CPU threads, per step, in four classes:
- matmul: fusions holding a dot or convolution (XLA's YNNPACK fusions carry the dots with
  their epilogues) and bare dots;
- layout copy: copy / transpose fusions (the heads-first and slot-major relayouts);
- elementwise and reductions: every other fusion (masks, softmax, norms, Adam);
- the ten costliest ops by name with their class.
Op time is summed over threads, so it exceeds the wall time on a multi-core machine.
Results: benchmarks/results/op_profile.json.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp

from acoid_jax import data, model, training
from acoid_jax.config import TrainConfig
from benchmarks import cpu_model
from benchmarks.embed_throughput import SIZES

WRAPPERS = ("ThunkExecutor", "SlinkyThreadPool", "Await")


def _computations(hlo: str) -> dict[str, str]:
    """{computation name: its body} of a compiled HLO module's text."""
    pattern = re.compile(r"\n%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", re.S)
    return {m.group(1): m.group(2) for m in pattern.finditer(hlo)}


def classify(name: str, body: str) -> str:
    if name.startswith(("dot", "convolution")) or " dot(" in body or "convolution(" in body:
        return "matmul"
    if name.startswith(("copy", "transpose", "wrapped_copy", "bitcast_transpose")):
        return "layout copy"
    return "elementwise and reductions"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--size", default="paper", choices=list(SIZES))
    ap.add_argument("--out", default="benchmarks/results/op_profile.json")
    args = ap.parse_args(argv)
    mcfg, tcfg = SIZES[args.size], TrainConfig(batch=args.batch)
    d = data.synthetic_pairs(args.batch, window=5, slots=32, feat_dim=64, seed=0, p_detect=0.85)
    pairs = jax.tree_util.tree_map(jnp.asarray, training.as_pairs(d))
    params = model.init(jax.random.key(0), mcfg, 64)
    opt = training.make_optimizer(tcfg)
    state = opt.init(params)
    stepper = training.make_stepper(opt, mcfg, tcfg)
    for _ in range(3):
        jax.block_until_ready(stepper.step(params, state, pairs))
    hlo = stepper.step.lower(params, state, pairs).compile().as_text()
    calls = dict(re.findall(r"%?([\w.\-]+) = [^\n]*calls=%?([\w.\-]+)", hlo))
    bodies = _computations(hlo)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        for _ in range(args.steps):
            jax.block_until_ready(stepper.step(params, state, pairs))
        jax.profiler.stop_trace()
        trace = sorted(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True))[-1]
        profile = jax.profiler.ProfileData.from_file(trace)
    per_op = collections.Counter()
    for plane in profile.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLAEigen"):  # XLA's compute threads
                continue
            for ev in line.events:
                if not any(w in ev.name for w in WRAPPERS):
                    per_op[ev.name] += ev.duration_ns / 1e6 / args.steps
    classes = collections.Counter()
    for name, ms in per_op.items():
        classes[classify(name, bodies.get(calls.get(name, ""), ""))] += ms
    total = sum(classes.values())
    print(f"{cpu_model()}, {args.size} size, {args.batch} pairs, microbatch {tcfg.microbatch}:")
    print(f"op time {total:.1f} ms per step (summed over threads)")
    for c, ms in classes.most_common():
        print(f"  {100 * ms / total:5.1f} %  {ms:8.1f} ms  {c}")
    top = [
        {"op": n, "ms": ms, "class": classify(n, bodies.get(calls.get(n, ""), ""))}
        for n, ms in per_op.most_common(10)
    ]
    for t in top:
        print(f"  {t['ms']:7.2f} ms  {t['class']:26s} {t['op']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"cpu": cpu_model(), "size": args.size, "batch": args.batch, "steps": args.steps,
           "microbatch": tcfg.microbatch, "op_ms_per_step": total,
           "classes_ms": dict(classes), "top": top}  # fmt: skip
    out.write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
