"""Table I of the paper: precision, recall, BIS (and F1) per scenario and method.

    python experiments/table1.py                 # full: 4 scenarios x 5 methods x 3 seeds
    python experiments/table1.py --quick         # tiny smoke version (minutes)
    python experiments/table1.py --scenarios normal-2 --seeds 0,1,2 --steps 3000
    python experiments/table1.py --data normal-2=data/cache/normal-2-<hash> \\
        --scenarios normal-2 --seeds 1 --steps 1600 --baseline-steps 1600 --batch 32
    python experiments/table1.py --merge        # the table of every finished part
    python experiments/table1.py --tag table1-long --extend table1-scale --steps 4000 ...

For every scenario: simulate (or reuse) the runs, build the dataset, train our model and
each baseline per training seed, choose every threshold on the validation run, score the
held-out test run with k = 4 nodes per round and 3 rounds (the paper's setting; ours and
ours_ne share one trained model and differ in the sharing policy; the baselines receive
random query nodes). The learning-free references (raw appearance and its temporal mean
as embeddings, scored by the same protocol with their own tau) are extra rows, and every
row of ours and the references carries the budget-free node accuracy.

The table is built from parts (one trained model of one scenario and seed, or one
scenario's references or floor), each written to experiments/results/<tag>.parts/ when
it finishes; a rerun skips the finished parts (`--fresh` redoes them; `--rescore`
scores the baseline parts again from their finished runs), so the table can be made in
pieces (a scenario or a seed at a time, other sessions, other processes),
and every run, or `--merge` alone, merges all finished parts into
experiments/results/<tag>.{csv,md} (default tag table1, table1-quick): mean ± std over
the seeds, and Welch's t-test of ours against ours_ne and every baseline. `--data`
takes built datasets (`python -m acoid_jax.dataset`, e.g. the >= 20k-pair ones) for
some scenarios instead of simulating them.
"""

from __future__ import annotations

import csv
import shutil
import sys
import time
from pathlib import Path

import _common as C

from acoid_jax import cli, pipeline

SCENARIOS = C.SCENARIOS


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--methods", default=",".join(C.METHODS))
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick: 0)")
    p.add_argument("--tag", default=None, help="output name (default table1 / table1-quick)")
    C.add_datasets_flag(p)
    p.add_argument(
        "--merge", action="store_true", help="only merge the finished parts into the table"
    )
    p.add_argument("--fresh", action="store_true", help="redo parts already finished")
    p.add_argument(
        "--extend",
        default=None,
        help="the run folders of another tag to go on from (copied where this tag has "
        "none): a shorter run of the same settings is continued to --steps (ours) or "
        "--baseline-steps, e.g. Table I's 1,600-step models to a plateau budget",
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="score the baseline parts asked for again, loading their finished runs",
    )
    return C.parse(p, argv)


def datasets(spec: str) -> dict[str, str]:
    """{scenario: dataset folder} of --data."""
    return C.datasets(spec, SCENARIOS)


# ------------------------------------------------------------------------------ parts
# A part is one training (ours: both policies; one baseline) of one scenario and seed,
# or the references or the floor of one scenario: its rows in <tag>.parts/<name>.csv,
# written when it finishes, so a stopped run loses at most the part it was in and
# parts run at different times (or in different processes) merge into one table.


def part_name(scen: str, what: str, seed: int | None = None) -> str:
    return f"{scen}-{what}" + ("" if seed is None else f"-s{seed}")


def read_parts(folder: Path) -> dict[str, list[dict]]:
    """{part name: rows} of every finished part (numbers as floats, seed as int)."""
    out = {}
    for path in sorted(folder.glob("*.csv")):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        for r in rows:
            for k, v in r.items():
                if k == "seed":
                    r[k] = int(v)
                elif k not in ("scenario", "method"):
                    r[k] = float(v) if v not in ("", None) else float("nan")
        out[path.stem] = rows
    return out


def write_part(folder: Path, name: str, rows: list[dict]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f"{name}.csv.tmp"
    C.write_csv(tmp, rows, FIELDS)
    tmp.replace(folder / f"{name}.csv")  # whole or absent


def plan(scenarios, methods, seeds) -> list[tuple[str, str, int | None]]:
    """Every part of the table: (scenario, what, seed); `what` is "floor", "references",
    "ours" (ours and ours_ne from one trained model) or a baseline."""
    ours = any(m in methods for m in ("ours", "ours_ne"))
    base = [m for m in methods if m not in ("ours", "ours_ne")]
    out = []
    for scen in scenarios:
        out += [(scen, "floor", None), (scen, "references", None)]
        for seed in seeds:
            out += [(scen, "ours", seed)] if ours else []
            out += [(scen, b, seed) for b in base]
    return out


def _extend(run: Path, work: Path, args) -> None:
    """With --extend TAG: a copy of TAG's run folder of the same name where `run` is
    absent (the other tag's run stays as it was); training then goes on from it
    (`pipeline.fit`: the same settings, a shorter budget)."""
    src = work / "runs" / args.extend / run.name if args.extend else None
    if src is not None and (src / "checkpoint.npz").is_file() and not run.exists():
        shutil.copytree(src, run)
        print(f"    {run.name}: going on from {src}")


def run_part(scen, what, seed, cfg, splits, methods, args, work, tag) -> list[dict]:
    head = {"scenario": scen, "seed": -1 if seed is None else seed}
    if what == "floor":  # on the test logs the dataset was built from
        logs = C.dataset_test_logs(args.data_of[scen]) if scen in args.data_of else None
        got = C.appearance_floor(cfg, logs)
        return [{**head, "method": FLOOR, **got}] if got else []
    if what == "references":
        got = C.reference_rows(cfg, splits, seed=0)
        return [{**head, "method": m, **r} for m, r in got.items()]
    if what == "ours":
        pol = [m for m in ("ours", "ours_ne") if m in methods]
        run = work / "runs" / tag / f"{scen}-s{seed}"
        _extend(run, work, args)
        got = C.ours_rows(cfg, splits, run, seed, policies=pol, references=False)
        return [{**head, "method": m, **r} for m, r in got.items()]
    run = work / "runs" / tag / f"{scen}-{what}-s{seed}"  # resumable, reusable (Fig. 4)
    if args.fresh and run.exists():
        shutil.rmtree(run)  # --fresh retrains, as it retrains ours
    _extend(run, work, args)
    return [{**head, "method": what, **C.baseline_row(what, cfg, splits, seed, args, out=run)}]


COLUMNS = (*C.METRICS, "node_acc")  # per scenario; node accuracy needs no budget
FLOOR = "appearance_nn_floor"  # the appearance-only mutual-NN matcher, all objects shared
FIELDS = [
    "scenario",
    "method",
    "seed",
    *C.METRICS,
    "tau",
    *C.DIAGNOSTICS,
    *C.BASELINE_DIAGNOSTICS,
]
TESTED = ("f1", "bis")  # Welch's t of ours against each other method on these


def markdown(rows: list[dict], scenarios, methods, note: str) -> str:
    floors = {r["scenario"]: r for r in rows if r["method"] == FLOOR}
    rows = [r for r in rows if r["method"] != FLOOR]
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
    lines += ["", *welch_table(rows, scenarios, methods)]
    return "\n".join(lines) + "\n"


def welch_table(rows: list[dict], scenarios, methods) -> list[str]:
    """Welch's t-test (two-sided) of ours against ours_ne and each baseline, per
    scenario, over the training seeds, on F1 and BIS."""
    others = [m for m in methods if m != "ours"]
    if "ours" not in methods or not others:
        return []
    lines = [
        "Welch's t-test of ours against each method over the training seeds (two-sided; "
        "diff = mean of ours minus mean of the other; needs >= 2 seeds on both sides):",
        "",
        "| scenario | ours vs | seeds | "
        + " | ".join(f"{k} diff | {k} t | {k} df | {k} p" for k in TESTED)
        + " |",
        "|---" * (3 + 4 * len(TESTED)) + "|",
    ]
    for s in scenarios:
        ours = [r for r in rows if r["scenario"] == s and r["method"] == "ours"]
        for m in others:
            them = [r for r in rows if r["scenario"] == s and r["method"] == m]
            if not ours or not them:
                continue
            cells = [s, m, f"{len(ours)} / {len(them)}"]
            for k in TESTED:
                w = C.welch([r[k] for r in ours], [r[k] for r in them])
                cells += [
                    f"{w.diff:+.4f}",
                    *(C.fmt(v, d) for v, d in ((w.t, 2), (w.df, 1), (w.p, 4))),
                ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def write(out: Path, tag: str, rows: list[dict], note: str) -> None:
    """<tag>.csv (every row of every finished part) and <tag>.md (the table of every
    scenario and method they hold, whichever run made them)."""
    C.write_csv(out / f"{tag}.csv", rows, FIELDS)
    have = {r["scenario"] for r in rows}
    shown = [s for s in SCENARIOS if s in have] + sorted(have - set(SCENARIOS))
    present = {r["method"] for r in rows}
    methods = [m for m in C.METHODS if m in present]
    (out / f"{tag}.md").write_text(markdown(rows, shown, methods, note))


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    scenarios = args.scenarios.split(",")
    methods = args.methods.split(",")
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    data = args.data_of = datasets(args.data)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("table1-quick" if args.quick else "table1")
    folder, t0 = out / f"{tag}.parts", time.perf_counter()
    todo = plan(scenarios, methods, seeds)
    done = {} if args.fresh else read_parts(folder)
    if args.rescore:  # the baseline parts of this plan are redone; their runs are reused
        again = {part_name(*t) for t in todo if t[1] in pipeline.BASELINE_NAMES}
        done = {k: v for k, v in done.items() if k not in again}
    if args.merge:
        todo = []
    cfg = C.scenario_config(scenarios[0], args, logs=work / "logs", cache=work / "cache")
    sizes = C.describe(cfg, args)
    left = [t for t in todo if part_name(*t) not in done]
    print(f"{tag}: {len(todo) - len(left)} of {len(todo)} parts finished; {sizes}")
    splits_of = {}
    for scen, what, seed in left:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        if scen not in splits_of:
            print(f"[{scen}] data ({time.perf_counter() - t0:.0f} s)")
            names = ("train", "val", "test")
            splits_of = {scen: pipeline.splits(cfg, data.get(scen), names, log=_indent)}
        print(f"[{scen}] {what}" + ("" if seed is None else f" seed {seed}"))
        got = run_part(scen, what, seed, cfg, splits_of[scen], methods, args, work, tag)
        write_part(folder, part_name(scen, what, seed), got)
        done[part_name(scen, what, seed)] = got
        write(out, tag, _rows(done), _note(args, argv, sizes, seeds, t0))
    write(out, tag, _rows(done), _note(args, argv, sizes, seeds, t0))
    print((out / f"{tag}.md").read_text())
    return 0


def _indent(msg: str) -> None:
    print("   ", msg)


def _rows(done: dict) -> list[dict]:
    """Every row of the finished parts, by scenario, method (ours, the references, the
    baselines, the floor), seed."""
    order = ("ours", "ours_ne", *C.REFERENCE_METHODS, *pipeline.BASELINE_NAMES, FLOOR)

    def key(r):
        scen = SCENARIOS.index(r["scenario"]) if r["scenario"] in SCENARIOS else len(SCENARIOS)
        return (
            scen,
            r["scenario"],
            order.index(r["method"]) if r["method"] in order else 99,
            r["seed"],
        )

    return sorted((r for rows in done.values() for r in rows), key=key)


def _note(args, argv, sizes, seeds, t0) -> str:
    return (
        f"Last command: `python experiments/table1.py {' '.join(argv or sys.argv[1:])}` "
        f"({(time.perf_counter() - t0) / 60:.1f} min); its sizes: {sizes}; seeds {seeds}. "
        "Merged from the finished parts in the .parts folder beside this file (one CSV "
        "per trained model, the references and the floor of each scenario). Direction "
        "collaborator -> ego (the paper's), k = 4 nodes per round, 3 rounds; mean ± std "
        "over training seeds (a single value: one seed so far; the seeds of each cell are in "
        "the t-test table); tau chosen on each scenario's validation split."
    )


if __name__ == "__main__":
    raise SystemExit(main())
