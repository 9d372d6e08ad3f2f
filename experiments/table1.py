"""Table I of the paper: precision, recall, BIS (and F1) per scenario and method.

    python experiments/table1.py                 # full: 4 scenarios x 5 methods x 3 seeds
    python experiments/table1.py --quick         # tiny smoke version (minutes)
    python experiments/table1.py --scenarios normal-2 --seeds 0,1,2 --steps 3000

For every scenario: simulate (or reuse) the runs, build the dataset, train our model and
each baseline per training seed, choose every threshold on the validation run, score the
held-out test run with k = 4 nodes per round and 3 rounds (the paper's setting; ours and
ours_ne share one trained model and differ in the sharing policy; the baselines receive
random query nodes). The learning-free references (raw appearance and its temporal mean
as embeddings, scored by the same protocol with their own tau) are extra rows, and every
row of ours and the references carries the budget-free node accuracy. Writes
experiments/results/table1{,-quick}.{csv,md}.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as C

from acoid_jax import cli, pipeline

SCENARIOS = ("normal-1", "normal-2", "normal-3", "crowd")


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--methods", default=",".join(C.METHODS))
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick: 0)")
    p.add_argument("--tag", default=None, help="output name (default table1 / table1-quick)")
    return C.parse(p, argv)


COLUMNS = (*C.METRICS, "node_acc")  # per scenario; node accuracy needs no budget


def markdown(rows: list[dict], floors: dict, scenarios, methods, note: str) -> str:
    lines = ["# Table I (reproduced)", "", note, ""]
    head = "| method | " + " | ".join(
        f"{s} P | {s} R | {s} F1 | {s} BIS | {s} node acc" for s in scenarios
    )
    lines += [head + " |", "|---" * (1 + len(COLUMNS) * len(scenarios)) + "|"]
    present = {r["method"] for r in rows}
    for m in [*methods, *(r for r in C.REFERENCE_METHODS if r in present)]:
        cells = []
        for s in scenarios:
            rs = [r for r in rows if r["scenario"] == s and r["method"] == m]
            cells += [C.mean_std([r.get(k, float("nan")) for r in rs]) for k in COLUMNS]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    cells = []
    for s in scenarios:
        f = floors.get(s, {})
        cells += [f"{f[k]:.4f}" if k in f else "–" for k in ("precision", "recall", "f1")]
        cells += ["–", "–"]
    lines.append("| appearance NN (floor, all objects shared) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write(out, tag, rows, floors, scenarios, methods, sizes: str, seeds, argv, t0) -> None:
    fields = [
        "scenario",
        "method",
        "seed",
        *C.METRICS,
        "tau",
        *C.DIAGNOSTICS,
        *C.BASELINE_DIAGNOSTICS,
    ]
    C.write_csv(out / f"{tag}.csv", rows, fields)
    done = [s for s in scenarios if s in floors]
    wall = time.perf_counter() - t0
    note = (
        f"Command: `python experiments/table1.py {' '.join(argv or sys.argv[1:])}`; "
        f"wall time {wall / 60:.1f} min; sizes: {sizes}; seeds {seeds}. Direction "
        "collaborator -> ego (the paper's), k = 4 nodes per round, 3 rounds; mean ± std "
        f"over training seeds. Scenarios finished: {', '.join(done)}."
    )
    (out / f"{tag}.md").write_text(markdown(rows, floors, done, methods, note))


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    scenarios = args.scenarios.split(",")
    methods = args.methods.split(",")
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("table1-quick" if args.quick else "table1")
    rows, floors, t0 = [], {}, time.perf_counter()
    sizes = None
    for scen in scenarios:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        if sizes is None:
            sizes = C.describe(cfg, args)
            print(f"{tag}: scenarios {scenarios}, methods {methods}, seeds {seeds}, {sizes}")
        print(f"[{scen}] data ({time.perf_counter() - t0:.0f} s)")
        splits = pipeline.splits(cfg, log=lambda s: print("   ", s))
        floors[scen] = C.appearance_floor(cfg)
        for seed in seeds:
            ours = [m for m in ("ours", "ours_ne") if m in methods]
            if ours:
                got = C.ours_rows(
                    cfg,
                    splits,
                    work / "runs" / tag / f"{scen}-s{seed}",
                    seed,
                    policies=ours,
                    references=seed == seeds[0],  # the references do not depend on it
                )
                rows += [{"scenario": scen, "method": m, "seed": seed, **r} for m, r in got.items()]
            for name in [m for m in methods if m not in ("ours", "ours_ne")]:
                row = C.baseline_row(name, cfg, splits, seed, args)
                rows.append({"scenario": scen, "method": name, "seed": seed, **row})
        # written after every scenario, so a long run that is stopped keeps what it has
        write(out, tag, rows, floors, scenarios, methods, sizes, seeds, argv, t0)
    print((out / f"{tag}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
