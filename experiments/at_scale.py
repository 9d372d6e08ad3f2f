"""Every method on one large dataset: ours, baselines and the learning-free references.

    python experiments/at_scale.py --data data/cache/normal-1-<hash> --methods ours,bdgm \\
        --steps 1600 --baseline-steps 1600 --batch 32 --tag normal-1-scale

The dataset comes from `python -m acoid_jax.dataset` (its train / val / test splits);
every method trains with the same batches budget, τ is chosen on the validation split,
and the test split is scored once, at k = 4 nodes per round and R = 3 rounds (the
paper's operating point). Writes experiments/results/at_scale-<tag>.{csv,md}.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as C

from acoid_jax import cli, pipeline


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--data", required=True, help="a built dataset folder")
    p.add_argument("--methods", default=",".join(C.METHODS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tag", default=None)
    return C.parse(p, argv)


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or Path(args.data).name
    splits = pipeline.splits(None, args.data, ("train", "val", "test"))
    cfg = C.scenario_config("normal-1", args, logs=work / "logs", cache=work / "cache")
    sizes = C.describe(cfg, args)
    methods = args.methods.split(",")
    rows, t0 = [], time.perf_counter()
    ours = [m for m in ("ours", "ours_ne") if m in methods]
    if ours:
        got = C.ours_rows(cfg, splits, work / "runs" / f"at_scale-{tag}", args.seed, policies=ours)
        rows += [{"method": m, "seed": args.seed, **r} for m, r in got.items()]
    for name in [m for m in methods if m not in ("ours", "ours_ne")]:
        row = C.baseline_row(name, cfg, splits, args.seed, args)
        rows.append({"method": name, "seed": args.seed, **row})
    fields = ["method", "seed", *C.METRICS, "tau", *C.DIAGNOSTICS, *C.BASELINE_DIAGNOSTICS]
    C.write_csv(out / f"at_scale-{tag}.csv", rows, fields)
    lines = [
        f"# Every method on {args.data} ({splits['train'].size} training pairs)",
        "",
        f"Command: `python experiments/at_scale.py {' '.join(argv or sys.argv[1:])}`; sizes "
        f"{sizes}; seed {args.seed}; wall {(time.perf_counter() - t0) / 60:.1f} min. "
        "Test split, collaborator -> ego, k = 4, R = 3, tau from the validation split.",
        "",
        "| method | precision | recall | F1 | BIS | node accuracy |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        acc = f"{r['node_acc']:.4f}" if "node_acc" in r else "n/a"
        vals = " | ".join(f"{r[k]:.4f}" for k in C.METRICS)
        lines.append(f"| {r['method']} | {vals} | {acc} |")
    (out / f"at_scale-{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
